"""How well the synthesizer imagines: PSNR and SSIM per candidate viewpoint on held-out episodes.

From the single real view of each step, every other viewpoint is imagined and compared with the
true image. Two trivial baselines sit in the same table: the mean training image of that viewpoint
(for a viewpoint the NeRF did not train on, the mean of the held-out data's own images: a baseline that
has seen the test scenes) and the real input view itself. PSNR is also computed over the *moving*
pixels alone (where the true image differs from that viewpoint's mean image), since a blurry mean
scene scores a high overall PSNR while getting the arm and the door wrong.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Collection
from pathlib import Path

import numpy as np
import torch

from viewimag.envs.dataset import MultiViewDataset
from viewimag.errors import UserError
from viewimag.run.figures import heldout_rows
from viewimag.synthesis.base import Scene, Synthesizer
from viewimag.synthesis.metrics import moving_mask, psnr, ssim


def baseline_means(meta, data: MultiViewDataset) -> tuple[np.ndarray, list[str]]:
    """The mean image of each viewpoint of ``data`` (V, H, W, 3) uint8: the NeRF's training mean where it
    trained on that viewpoint, else the mean of every recorded step of ``data``; and the names of the latter."""
    trained = {v.name: i for i, v in enumerate(meta.viewpoints)}
    held_out = [n for n in data.viewpoint_names if n not in trained]
    means = []
    for j, name in enumerate(data.viewpoint_names):
        if name in trained:
            means.append(meta.mean_images[trained[name]])
        else:
            rows = np.concatenate([data.group(e)["images"][:, j] for e in range(len(data))]).astype(np.float64)
            means.append(rows.mean(0).round().astype(np.uint8))
    return np.stack(means), held_out


def evaluate(synth: Synthesizer, data: MultiViewDataset, mean_images: np.ndarray, real_view: str = "front",
             stride: int = 5, log=print, episodes: int | None = None, held_out_means: Collection[str] = ()) -> dict:
    """Scores per viewpoint (every viewpoint of ``data`` but the real one) of ``synth`` and the baselines,
    on every ``stride``-th agent step of the first ``episodes`` episodes (all by default; a few training
    episodes give the generalisation gap). On data recorded every k-th step, ``stride`` is a multiple of k.
    ``mean_images``: one per viewpoint of ``data``; ``held_out_means``: the viewpoints whose mean image is the
    held-out data's own (:func:`baseline_means`)."""
    if real_view not in data.viewpoint_names:
        raise UserError(f"{data.path}: has no '{real_view}' view to imagine from; views: {data.viewpoint_names}")
    episodes = len(data) if episodes is None else episodes
    if not 1 <= episodes <= len(data) or stride < 1:
        raise UserError(f"{data.path}: cannot evaluate {episodes} episode(s) every {stride} step(s); it has "
                        f"{len(data)} episodes, and the stride must be at least 1")
    if stride % data.frame_every:
        raise UserError(f"{data.path} records one step in {data.frame_every} (collect --every {data.frame_every}): the "
                        f"stride counts agent steps and must be a multiple of {data.frame_every} (got {stride})")
    rows_per = stride // data.frame_every  # recorded rows between two evaluated steps
    real = data.viewpoint_names.index(real_view)
    targets = [i for i in range(len(data.viewpoint_names)) if i != real]
    target_vps = [data.viewpoints[i] for i in targets]
    preds, trues, inputs = [], [], []
    for e in range(episodes):
        g = data.group(e)
        images = torch.from_numpy(g["images"][::rows_per])
        c2w = torch.from_numpy(g["c2w"][()]).float()[None, real:real + 1].expand(len(images), -1, -1, -1)
        K = torch.from_numpy(g["intrinsics"][()]).float()[None, real:real + 1].expand(len(images), -1, -1, -1)
        states, xml = g["states"][::rows_per], str(g.attrs["model_xml"])
        proprio = torch.from_numpy(g["proprio"][::rows_per])
        for i in range(0, len(images), 8):
            c = slice(i, i + 8)
            part = Scene(images[c, real:real + 1], c2w[c], K[c], states[c], [xml] * len(states[c]), proprio[c])
            preds.append(synth.synthesize(part, target_vps).cpu())
        trues.append(images[:, targets])
        inputs.append(images[:, real])
        log(f"  episode {e + 1}/{episodes}: {len(images)} steps")
    pred = torch.cat(preds).float() / 255
    true = torch.cat(trues).float() / 255
    real_img = torch.cat(inputs).float() / 255
    mean = torch.from_numpy(mean_images[targets]).float() / 255
    rows = {}
    for j, i in enumerate(targets):
        p, t = pred[:, j], true[:, j]
        m = mean[j].expand_as(t)
        mask = moving_mask(t, m)
        moves = bool(mask.any())  # a viewpoint that sees nothing move (e.g. blocked by an occluder) has no moving PSNR
        rows[data.viewpoint_names[i]] = {
            "psnr": psnr(p, t), "ssim": ssim(p, t), "psnr_moving": psnr(p, t, mask) if moves else None,
            "mean_psnr": psnr(m, t), "mean_ssim": ssim(m, t), "mean_psnr_moving": psnr(m, t, mask) if moves else None,
            "input_psnr": psnr(real_img, t), "input_ssim": ssim(real_img, t),
            "moving_fraction": float(mask.float().mean()),
            "mean_from": "held-out" if data.viewpoint_names[i] in held_out_means else "training",
        }
    return {"steps": len(pred), "episodes": episodes, "stride": stride, "real_view": real_view, "viewpoints": rows}


def table(results: dict) -> str:
    head = (f"{'viewpoint':<10} {'PSNR':>6} {'SSIM':>5} {'PSNRmov':>7} | {'mean PSNR':>9} {'SSIM':>5} {'PSNRmov':>7} | "
            f"{'input PSNR':>10} {'SSIM':>5} | {'gain mov':>8}")
    lines, gains, still = [head, "-" * len(head)], [], []
    novel = [name for name, r in results["viewpoints"].items() if r.get("mean_from") == "held-out"]
    for name, r in results["viewpoints"].items():
        if r["psnr_moving"] is None:
            still.append(name)
            mov, mean_mov, gain = f"{'-':>7}", f"{'-':>7}", f"{'-':>8}"
        else:
            gains.append(r["psnr_moving"] - r["mean_psnr_moving"])
            mov, mean_mov, gain = f"{r['psnr_moving']:7.2f}", f"{r['mean_psnr_moving']:7.2f}", f"{gains[-1]:+8.2f}"
        label = name + ("*" if name in novel else "")
        lines.append(f"{label:<10} {r['psnr']:6.2f} {r['ssim']:5.3f} {mov} | {r['mean_psnr']:9.2f} "
                     f"{r['mean_ssim']:5.3f} {mean_mov} | {r['input_psnr']:10.2f} {r['input_ssim']:5.3f} | {gain}")
    if gains:
        lines.append(f"moving-pixel gain over the mean image: min {min(gains):+.2f} dB, mean {np.mean(gains):+.2f} dB "
                     f"({sum(g >= 3 for g in gains)}/{len(gains)} viewpoints >= +3 dB)")
    if novel:
        lines.append(f"* not a training viewpoint of the NeRF ({len(novel)}): "
                     "its mean image is the held-out data's own")
    if still:
        lines.append(f"nothing moves in {len(still)} viewpoint(s), left out of the gain: {', '.join(still)}")
    return "\n".join(lines)


def write(results: dict, out: str | Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    return out


def heldout_table(runs: dict[str, list[dict]]) -> str:
    """NeRF runs side by side: each run's last held-out scores, and its mean gain against the first run's
    at the iterations both scored (an A/B at a glance: how far ahead, and at how many of the points)."""
    rows = {label: heldout_rows(m) for label, m in runs.items()}
    base = next(iter(rows))
    width = max(len(label) for label in rows)
    lines = [f"{'run':<{width}} {'iteration':>9} {'mean gain':>9} {'weakest':>8} | vs {base}", "-" * (width + 40)]
    for label, r in rows.items():
        last = max(r)
        common = sorted(set(r) & set(rows[base]))
        diffs = [r[i][0] - rows[base][i][0] for i in common]
        versus = (f"{np.mean(diffs):+.2f} dB over {len(common)} points, ahead at {sum(d > 0 for d in diffs)}"
                  if label != base and common else "")
        lines.append(f"{label:<{width}} {last:>9} {r[last][0]:>+9.2f} {r[last][1]:>+8.2f} | {versus}")
    return "\n".join(lines)


def open_eval_data(path: str | Path, meta):
    """The dataset at ``path``, open, once it is checked to fit the NeRF whose metadata is ``meta`` (its task, and
    named cameras among those it was trained on); else a UserError. The caller closes it (a context manager)."""
    data = MultiViewDataset(path)
    trained = {v.name for v in meta.viewpoints}
    unknown = [v.name for v in data.viewpoints if v.name not in trained and not v.is_free]
    if data.task != meta.task or unknown:
        data.close()
        raise UserError(f"{path}: task {data.task} with views {', '.join(data.viewpoint_names[:3])}... does not "
                        f"match the NeRF's training data (task {meta.task}, {len(meta.viewpoints)} views): "
                        + (f"named cameras {', '.join(unknown)} were not among them" if unknown else "another task"))
    return data


def compare_runs(runs: list[str], out: str | None = None) -> list[str]:
    """train-nerf runs (with --eval-data) compared: their held-out curves in one figure, and a table (the lines to
    print)."""
    from viewimag.run.figures import heldout_curve
    from viewimag.run.logger import read_metrics

    curves = {}
    for d in runs:
        label = Path(d).name if Path(d).name not in curves else d
        curves[label] = read_metrics(Path(d) / "metrics.jsonl")
        if not heldout_rows(curves[label]):
            raise UserError(f"{d}: no held-out scores in its metrics.jsonl (train-nerf --eval-data records them); "
                            "plot takes sweep directories or train-nerf runs")
    path = Path(out or Path(runs[0]) / "heldout_compare")
    return [str(heldout_curve(curves, path.with_suffix(".png"))), heldout_table(curves)]


# The command line: ``viewimag eval-nerf``'s options and what it runs (viewimag/cli.py lists the commands), and
# the options it shares with nerf-figure.
def add_synthesizer_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="nerf.pt of a train-nerf run")
    p.add_argument("--data", required=True, help="held-out multi-view dataset (other seeds)")
    p.add_argument("--synthesizer", default="nerf", help="nerf, oracle, or package.module:Class")
    p.add_argument("--real-view", default="front")
    p.add_argument("--samples", type=int, help="nerf: workspace samples per ray (default: 1.25x as trained)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:1 ...")


def load_synthesizer(args: argparse.Namespace):
    """The synthesizer the options name, and its checkpoint's metadata (mean images, training views)."""
    from viewimag.device import resolve_device
    from viewimag.synthesis import make_synthesizer
    from viewimag.synthesis.base import SynthesisConfig
    from viewimag.synthesis.nerf import load_model

    device = resolve_device(args.device, "--device")
    _, meta = load_model(args.checkpoint)
    options = {} if args.samples is None else {"samples": args.samples}
    print(f"{args.synthesizer} synthesizer on {device}", flush=True)
    return make_synthesizer(SynthesisConfig(args.synthesizer, args.checkpoint, options), device), meta


def view_indices(data: MultiViewDataset, names: list[str], flag: str) -> list[int]:
    """Indices of the named viewpoints of ``data``; an unknown name is a UserError naming ``flag``."""
    unknown = [n for n in names if n not in data.viewpoint_names]
    if unknown:
        raise UserError(f"{flag}: {data.path} has no viewpoint {unknown}; valid: {', '.join(data.viewpoint_names)}")
    return [data.viewpoint_names.index(n) for n in names]


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_synthesizer_arguments(p)
    p.add_argument("--out", required=True, help=".json results")
    p.add_argument("--stride", type=int, default=5,
                   help="evaluate every k-th agent step (a multiple of collect --every)")
    p.add_argument("--episodes", type=int, help="evaluate the first N episodes (default: all)")


def main(args: argparse.Namespace) -> None:
    from viewimag.run.logger import provenance

    synth, meta = load_synthesizer(args)
    with open_eval_data(args.data, meta) as data:
        means, held_out = baseline_means(meta, data)
        results = evaluate(synth, data, means, args.real_view, args.stride, episodes=args.episodes,
                           held_out_means=held_out)
    results.update(checkpoint=args.checkpoint, data=args.data, synthesizer=args.synthesizer,
                   samples=getattr(synth, "samples", None), provenance=provenance())
    print(table(results))
    print(write(results, args.out))
