"""What the NeRF renderer's settings cost and give (docs/view-synthesis-experiments.md, "Cheaper imagined views").

Each setting is a JSON object: ``samples`` (workspace samples per ray) and ``occ`` (keyword arguments of
``ViewNeRF.occupancy``: ``res``, ``threshold``, ``coarse``). For each, on held-out data from the front view:

1. ``--score``: field evaluations (rows through the MLP's trunk: the occupancy grid's and the render's) per
   imagined view (one target per step, as the agent asks) and per 22-candidate pool, and the held-out PSNR and
   moving-pixel PSNR averaged over the viewpoints (what ``eval-nerf --stride 10`` scores). A count, not a time:
   it does not move with the machine's load.
2. ``--time A B``: seconds per imagined view and per pool, A and B alternating state by state in one process.

The held-out data: ``make data/lift_eval.h5``.

    OMP_NUM_THREADS=1 python scripts/renderer_settings_probe.py --score '{}' '{"samples": 40, "occ": {"coarse": 0.5}}'
    OMP_NUM_THREADS=1 python scripts/renderer_settings_probe.py --time '{}' '{"samples": 40, "occ": {"coarse": 0.5}}'
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import time

import numpy as np
import torch

from viewimag.analysis import nerf_eval
from viewimag.analysis.views import step_scene
from viewimag.envs.dataset import MultiViewDataset
from viewimag.synthesis import make_synthesizer
from viewimag.synthesis.base import Scene, SynthesisConfig
from viewimag.synthesis.nerf import load_model
from viewimag.synthesis.nerf.model import ViewNeRF

OCCUPANCY, DENSITY = ViewNeRF.occupancy, ViewNeRF.workspace_density
rows = [0]


def counted_density(self, latent, x):
    rows[0] += x.shape[0] * x.shape[1]
    return DENSITY(self, latent, x)


def synthesizer(checkpoint: str, setting: dict):
    options = {"samples": setting["samples"]} if "samples" in setting else {}
    return make_synthesizer(SynthesisConfig("nerf", checkpoint, options), "cpu")


def use(setting: dict) -> None:
    ViewNeRF.occupancy = functools.partialmethod(OCCUPANCY, **setting.get("occ", {}))


def states(data: MultiViewDataset, episodes: tuple[int, ...], first: int, every: int) -> list[Scene]:
    real = data.viewpoint_names.index("front")
    groups = [data.group(e) for e in episodes]
    return [step_scene(g, k, real) for g in groups for k in range(first, len(g["images"]), every)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default="models/nerf-lift/nerf.pt")
    p.add_argument("--data", default="data/lift_eval.h5")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--score", nargs="+", metavar="SETTING")
    mode.add_argument("--time", nargs=2, metavar="SETTING")
    args = p.parse_args()
    torch.set_num_threads(1)
    data = MultiViewDataset(args.data)
    targets = [v for v in data.viewpoints if v.name.startswith("v22")]
    if args.score:
        _, meta = load_model(args.checkpoint)
        means, held = nerf_eval.baseline_means(meta, data)
        ViewNeRF.workspace_density = counted_density
        scenes = states(data, (1,), 0, 5)
        for setting in map(json.loads, args.score):
            use(setting)
            synth = synthesizer(args.checkpoint, setting)
            rows[0] = 0
            for k, scene in enumerate(scenes):
                synth.synthesize(scene, [targets[k % len(targets)]])
            one, rows[0] = rows[0] / len(scenes), 0
            for scene in scenes[:5]:
                synth.synthesize(scene, targets)
            pool = rows[0] / 5
            r = nerf_eval.evaluate(synth, data, means, "front", 10, log=lambda *_: None, held_out_means=held)
            psnr = np.mean([v["psnr"] for v in r["viewpoints"].values()])
            moving = np.mean([v["psnr_moving"] for v in r["viewpoints"].values()])
            print(f"{json.dumps(setting)}: {one / 1e3:.1f}k rows per view, {pool / 1e3:.1f}k per pool, "
                  f"PSNR {psnr:.3f}, moving-pixel PSNR {moving:.3f} ({r['steps']} held-out steps)", flush=True)
        return
    settings = [json.loads(s) for s in args.time]
    synths = [synthesizer(args.checkpoint, s) for s in settings]
    scenes = states(data, (2, 3), 4, 8)

    def timed(i: int, scene: Scene, views) -> float:
        use(settings[i])
        t0 = time.perf_counter()
        synths[i].synthesize(scene, views)
        return time.perf_counter() - t0

    for i in (0, 1):  # warm-up: rays, room segments and kernels of both
        timed(i, scenes[0], targets), timed(i, scenes[0], targets[:1])
    one, pool = ([], []), ([], [])
    for k, scene in enumerate(scenes):
        order = (0, 1) if k % 2 else (1, 0)
        for i in order:
            one[i].append(timed(i, scene, [targets[k % len(targets)]]))
        for i in order if k % 3 == 0 else ():
            pool[i].append(timed(i, scene, targets))
    for i in (0, 1):
        print(f"{args.time[i]}: one view {statistics.median(one[i]) * 1e3:.1f} ms (median of {len(one[i])}), "
              f"22-view pool {statistics.median(pool[i]):.3f} s (median of {len(pool[i])})")
    print(f"B against A: one view {statistics.median(one[0]) / statistics.median(one[1]):.2f}x, "
          f"pool {statistics.median(pool[0]) / statistics.median(pool[1]):.2f}x faster")


if __name__ == "__main__":
    main()
